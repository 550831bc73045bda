"""MuJoCo glue of the terrain model: foot kinematics in, generalised forces out.

Used between ``mj_step1`` (positions and velocities done: kinematics, M factorised,
bias forces) and ``mj_step2`` (acceleration and semi-implicit Euler integration), so that
the terrain force of every physics step is computed by us, not by MuJoCo's soft contact.
The forces act at the foot sphere centres (the controllers' contact points) and enter as
``qfrc_applied += J^T f``, which is what ``mj_applyFT`` would add.
"""

from __future__ import annotations

import mujoco
import numpy as np

from sbip_sim.terrain import Terrain


class TerrainContact:
    """Applies ``terrain`` to the sites ``site_ids`` of a MuJoCo model.

    Args:
        mj_model: the compiled model (Euler integrator expected).
        site_ids: one site per foot sphere centre.
        terrain: the terrain model (sphere radius included).
    """

    def __init__(self, mj_model: mujoco.MjModel, site_ids: np.ndarray, terrain: Terrain) -> None:
        self.model = mj_model
        self.sites = np.asarray(site_ids, dtype=int)
        self.terrain = terrain
        self.dt = float(mj_model.opt.timestep)
        n, nv = len(self.sites), mj_model.nv
        self.jacobian = np.zeros((3 * n, nv))
        self._jac_site = np.zeros((3, nv))
        self._minv_jt = np.zeros((3 * n, nv))
        self._qfrc_smooth = np.zeros((1, nv))
        self._acc_free = np.zeros((1, nv))
        self.positions = np.zeros((n, 3))
        self.velocities = np.zeros((n, 3))
        self.qfrc_terrain = np.zeros(nv)

    def update_kinematics(self, data: mujoco.MjData) -> None:
        """Foot positions, Jacobians and velocities at the current state of ``data``."""
        for i, site in enumerate(self.sites):
            mujoco.mj_jacSite(self.model, data, self._jac_site, None, int(site))
            self.jacobian[3 * i : 3 * i + 3] = self._jac_site
        self.positions[:] = data.site_xpos[self.sites]
        self.velocities[:] = (self.jacobian @ data.qvel).reshape(-1, 3)

    def apply(self, data: mujoco.MjData, qfrc_other: np.ndarray) -> np.ndarray:
        """Compute the terrain forces and write ``qfrc_applied = qfrc_other + J^T f``.

        Args:
            data: MuJoCo data after ``mj_step1``.
            qfrc_other: generalised forces the step will apply besides the terrain
                (joint torques, external pushes) (nv,).

        Returns:
            The foot forces (n, 3), world [N].
        """
        self.update_kinematics(data)
        terrain = self.terrain
        touching = np.any(terrain.signed_distance(self.positions) < 0.0)
        if touching and terrain.params.scheme == "implicit":
            # Velocities at the end of the step without terrain (and without constraint)
            # forces, and the feet's Delassus matrix A = J M^-1 J^T.
            self._qfrc_smooth[0] = qfrc_other + data.qfrc_passive - data.qfrc_bias
            mujoco.mj_solveM(self.model, data, self._acc_free, self._qfrc_smooth)
            free = self.jacobian @ (data.qvel + self.dt * self._acc_free[0])
            mujoco.mj_solveM(self.model, data, self._minv_jt, self.jacobian)
            delassus = self.jacobian @ self._minv_jt.T
            forces = terrain.step(
                self.positions, self.velocities, self.dt, free.reshape(-1, 3), delassus
            )
        else:
            forces = terrain.step(self.positions, self.velocities, self.dt)
        self.qfrc_terrain[:] = forces.ravel() @ self.jacobian
        data.qfrc_applied[:] = qfrc_other + self.qfrc_terrain
        return forces
