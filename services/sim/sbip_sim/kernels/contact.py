"""MuJoCo glue of the terrain force (``TerrainContact``): foot kinematics in, J^T f out.

Runs after ``mj_step1`` (kinematics done, M factorised, bias forces known): the foot
Jacobians and velocities, for the implicit scheme the feet's free velocities and
Delassus matrix ``A = J M^-1 J^T`` (through ``mj_solveM``), the terrain step, and
``qfrc_applied = qfrc_other + J^T f``.
"""

from __future__ import annotations

import numpy as np

from sbip_sim.kernels.blas import mm
from sbip_sim.kernels.native import mj_jac_site, mj_solve_m, njit
from sbip_sim.kernels.terrain_force import signed_distance, terrain_step


@njit(cache=True)
def kinematics(mp, dp, sites, qvel, site_xpos, ct):
    """TerrainContact.update_kinematics: J (3n x nv), positions, velocities = J qvel."""
    n_feet = sites.shape[0]
    nv = qvel.shape[0]
    jac, jp = ct.jacobian, ct.jacobian.ctypes.data
    for i in range(n_feet):
        mj_jac_site(mp, dp, jp + 8 * 3 * i * nv, 0, np.int32(sites[i]))  # no jacr
        for k in range(3):
            ct.positions[3 * i + k] = site_xpos[sites[i], k]
    mm(jac, 0, nv, 1, qvel, 0, 1, 1, ct.velocities, 0, 3 * n_feet, nv, 1)


@njit(cache=True, inline="always")
def _free_velocity_and_delassus(mp, dp, mjd, qfrc_other, m3, tp, ct, ws):
    """ws.free: foot velocities at the end of the step without terrain (and constraint)
    forces; ws.delassus: J M^-1 J^T."""
    qvel, jac = mjd.qvel, ct.jacobian
    nv = qvel.shape[0]
    qs, acc = ws.qsmooth, ws.acc
    for j in range(nv):
        qs[j] = (qfrc_other[j] + mjd.qfrc_passive[j]) - mjd.qfrc_bias[j]
    mj_solve_m(mp, dp, acc.ctypes.data, qs.ctypes.data, np.int32(1))
    for j in range(nv):
        qs[j] = qvel[j] + tp.dt * acc[j]  # qvel + dt * acc_free
    mm(jac, 0, nv, 1, qs, 0, 1, 1, ws.free, 0, m3, nv, 1)
    minv = ws.minv_jt
    mj_solve_m(mp, dp, minv.ctypes.data, jac.ctypes.data, np.int32(m3))
    # J @ minv_jt.T (the second operand F-ordered)
    mm(jac, 0, nv, 1, minv, 0, 1, nv, ws.delassus, 0, m3, nv, m3)


@njit(cache=True)
def contact_apply(mp, dp, mjd, sites, qfrc_other, tp, st, ct, ws):
    """TerrainContact.apply after mj_step1: terrain forces into ``qfrc_applied``."""
    qvel, qfrc_applied = mjd.qvel, mjd.qfrc_applied
    n_feet = sites.shape[0]
    nv = qvel.shape[0]
    m3 = 3 * n_feet
    kinematics(mp, dp, sites, qvel, mjd.site_xpos, ct)
    jac = ct.jacobian
    signed_distance(ct.positions, n_feet, tp.normal, tp.origin, tp.radius, ws.t1, ws.dist)
    touching = False
    for i in range(n_feet):
        touching |= ws.dist[i] < 0.0
    implicit = touching and tp.implicit
    if implicit:
        _free_velocity_and_delassus(mp, dp, mjd, qfrc_other, m3, tp, ct, ws)
    ok = terrain_step(ct.positions, ct.velocities, ws.free, ws.delassus, implicit, tp, st, ws)
    mm(st.forces, 0, 1, 1, jac, 0, nv, 1, ct.qfrc_terrain, 0, 1, m3, nv)
    for j in range(nv):
        qfrc_applied[j] = qfrc_other[j] + ct.qfrc_terrain[j]
    return ok
