"""The pendulum models of a step's footsteps: the rest of the current one and the future
ones, linearised or with the estimated terrain's vertical mass-spring-damper (8)."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from sbip_planner.lip import GRAVITY, StepModel
from sbip_planner.params import PlannerParams
from sbip_planner.terrain_belief import TerrainBelief


class StepModels:
    """Builds the footsteps' :class:`StepModel` each tick.

    Holds what carries over between ticks: the SBIP vertical state latched at the start
    of each footstep (the future footsteps start from it) and the last future model (its
    arguments rarely change, so it is rebuilt only when they do).

    Args:
        p: the planner's settings.
        mass: robot mass [kg].
        n_feet: number of feet.
        n_step: feet in stance during a footstep (a trot: the feet of the other pair).
    """

    def __init__(self, p: PlannerParams, mass: float, n_feet: int, n_step: int) -> None:
        self.p = p
        self.mass = mass
        self.n_feet = n_feet
        self.n_step = n_step
        self._future: tuple[bytes, StepModel] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the latched vertical state (a new run)."""
        self._touchdown: tuple[float, float] | None = None

    @property
    def touchdown(self) -> tuple[float, float] | None:
        """The vertical state (delta, deltadot) latched at the start of this footstep (None:
        none yet)."""
        return self._touchdown

    def latch_touchdown(
        self,
        terrain: dict[str, Any] | None,
        feet_vel: np.ndarray,
        contact: np.ndarray,
        normal: np.ndarray,
        acc: np.ndarray | None,
    ) -> None:
        """Keep the vertical state at the start of a footstep (see :meth:`vertical_state`)."""
        self._touchdown = self.vertical_state(terrain, feet_vel, contact, normal, acc)

    def models(
        self,
        t_rem: float,
        belief: TerrainBelief,
        terrain: dict[str, Any] | None,
        feet_vel: np.ndarray,
        contact_now: np.ndarray,
        time_varying: bool,
        acc: np.ndarray | None,
    ) -> tuple[StepModel, StepModel]:
        """The pendulum of the rest of the current footstep (``t_rem`` [s]) and of the
        future ones: linearised, or (``time_varying``) with the terrain's vertical
        mass-spring-damper (8) on the stance feet."""
        p, h_pend = self.p, belief.h_pend
        if not time_varying:
            return StepModel.linear(t_rem, h_pend), self._future_model((p.swing_duration, h_pend))
        kp, kd = float(terrain["kp_est"]), max(float(terrain.get("kd_est", 0.0)), 0.0)
        n_now = int(contact_now.sum())
        d_now, dd_now = self.vertical_state(terrain, feet_vel, contact_now, belief.normal, acc)
        current = StepModel.time_varying(
            t_rem, h_pend, n_now * kp, n_now * kd, self.mass, d_now, dd_now, p.vertical_substeps
        )
        n_step = self.n_step
        if self._touchdown is None:
            td = (self.mass * GRAVITY / (n_step * kp), 0.0)  # equilibrium until seen
        else:
            td = self._touchdown
        future = self._future_model(
            (
                p.swing_duration,
                h_pend,
                n_step * kp,
                n_step * kd,
                self.mass,
                td[0],
                td[1],
                p.vertical_substeps,
            )
        )
        return current, future

    def _future_model(self, args: tuple) -> StepModel:
        """The future footsteps' model, rebuilt only when its arguments change.

        ``(duration, height)`` is the linearised model, a longer tuple the time-varying
        one; the cache compares the arguments bit for bit, so a hit is the same model.
        """
        key = struct.pack(f"{len(args)}d", *args)
        if self._future is None or self._future[0] != key:
            if len(args) == 2:
                model = StepModel.linear(*args)
            else:
                model = StepModel.time_varying(*args[:-1], int(args[-1]))
            self._future = (key, model)
        return self._future[1]

    def vertical_state(
        self,
        terrain: dict[str, Any],
        feet_vel: np.ndarray,
        contact: np.ndarray,
        normal: np.ndarray,
        acc: np.ndarray | None,
    ) -> tuple[float, float]:
        """SBIP vertical state (delta, deltadot) of the stance feet.

        The rate is ``-n . v_foot`` (forward kinematics) averaged over the stance feet. The
        penetration is, with ``vertical_state = "penetration"``, the estimator's mean
        stance penetration (measured from each foot's scheduled touchdown, so it starts at
        0 even for a foot that landed early); with ``"force"`` (default) the one that makes
        the model's force ``k delta + d deltadot`` equal the measured total normal force
        ``m n . (a + g)`` (``acc``: the filtered IMU), which is what enters (6).
        """
        if not contact.any():
            return 0.0, 0.0
        dd = float(-(feet_vel[contact] @ normal).mean())
        if self.p.vertical_state == "force" and acc is not None:
            n = int(contact.sum())
            kp = float(terrain["kp_est"])
            kd = max(float(terrain.get("kd_est", 0.0)), 0.0)
            force = self.mass * float(normal @ (acc + np.array([0.0, 0.0, GRAVITY])))
            return max((force - n * kd * dd) / (n * kp), 0.0), dd
        pen = np.asarray(terrain.get("penetration", np.zeros(self.n_feet)), dtype=float)
        return float(pen[contact].mean()), dd
